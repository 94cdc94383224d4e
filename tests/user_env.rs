//! A user's own Gymnasium environment, registered by a module on PYTHONPATH and named
//! `gym:<module>:<id>`, through env-check, envs, and training with both algorithms.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

mod common;

use common::{tempdir, text};
use std::path::Path;
use std::process::{Command, Output};

fn fixtures() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures"))
}

fn bench(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tdmpc-bench")).args(args).env("PYTHONPATH", fixtures()).output().unwrap()
}

#[test]
fn a_module_registered_env_is_a_task_and_bad_ones_say_why() {
    let ok = bench(&["env-check", "gym:myenvs:MyLine-v0", "--seed", "1"]);
    assert!(ok.status.success(), "{}", text(&ok));
    assert!(text(&ok).contains("episode length: 50 agent steps"), "{}", text(&ok));
    // Listed and suggested as they are used: with the module that registers them.
    let listed = bench(&["envs", "--family", "gym", "--import", "myenvs"]);
    assert!(text(&listed).contains("gym:myenvs:MyLine-v0\t2\t1\t1"), "{}", text(&listed));
    assert!(!text(&listed).contains("gym:MyLine-v0"), "{}", text(&listed));
    let typo = bench(&["env-check", "gym:myenvs:MyLin-v0"]);
    assert!(text(&typo).contains("did you mean gym:myenvs:MyLine-v0"), "{}", text(&typo));

    let missing = bench(&["env-check", "gym:nosuchmodule:MyLine-v0"]);
    assert!(!missing.status.success());
    let message = text(&missing);
    assert!(message.contains("No module named 'nosuchmodule'") && message.contains("PYTHONPATH"), "{message}");
    assert!(!message.contains("Traceback"), "the import error's message, not a traceback: {message}");
    let unsupported = bench(&["env-check", "gym:myenvs:Texty-v0"]);
    let message = text(&unsupported);
    assert!(!unsupported.status.success() && message.contains("observation space Text"), "{message}");
    assert!(!message.contains("Traceback"), "{message}");
    // MyLine has no rgb_array mode, so no pixels: refused, and nothing is left behind - no
    // new directory (parents included), no lock file in a directory that was there.
    let root = tempdir("user-env", "blind");
    let yours = root.join("yours");
    std::fs::create_dir(&yours).unwrap();
    std::fs::write(yours.join("notes.txt"), "mine").unwrap();
    for out in [root.join("new/run"), yours.clone()] {
        let blind = bench(&["train", "--task", "gym:myenvs:MyLine-v0@pixels", "--out", out.to_str().unwrap()]);
        let message = text(&blind);
        assert!(!blind.status.success() && message.contains("gym:myenvs:MyLine-v0 cannot render"), "{message}");
        assert!(!message.contains("Traceback"), "{message}");
    }
    let left: Vec<_> = walk(&root);
    assert_eq!(left, [yours.clone(), yours.join("notes.txt")], "only what was there");
    assert_eq!(std::fs::read_to_string(yours.join("notes.txt")).unwrap(), "mine");
    let unregistered = bench(&["env-check", "gym:MyLine-v0"]);
    assert!(text(&unregistered).contains("gym:<module>:MyLine-v0"), "{}", text(&unregistered));
}

/// A short run of `algo` on `task` into `out`: (env steps, eval_every, eval episodes), the
/// first `seed_steps` agent steps random; TD-MPC reduced, SAC on SB3's defaults.
fn train_briefly(
    out: &Path,
    algo: &str,
    task: &str,
    (env_steps, every, episodes): (u64, u64, u64),
    seed_steps: u64,
) -> Output {
    let (env_steps, every, episodes) = (env_steps.to_string(), every.to_string(), episodes.to_string());
    let seeding = match algo {
        "tdmpc" => format!("seed_steps={seed_steps}"),
        _ => format!("learning_starts={seed_steps}"),
    };
    let reduced: &[&str] = match algo {
        "tdmpc" => &["--set", "num_samples=32", "--set", "num_elites=4", "--set", "mlp_dim=32"],
        _ => &["--set", "sac_protocol=sb3"],
    };
    let args = ["train", "--algo", algo, "--task", task, "--env-steps", &env_steps, "--eval-every", &every];
    let rest = ["--eval-episodes", &episodes, "--threads", "1", "--set", &seeding, "--out", out.to_str().unwrap()];
    bench(&[&args[..], &rest[..], reduced].concat())
}

/// A small TD-MPC on `task` into `out`, one evaluation episode, 100 random seed steps, then `extra`.
fn tiny_tdmpc(task: &str, out: &Path, extra: &[&str]) -> Output {
    let out = out.to_str().unwrap();
    let args = ["train", "--algo", "tdmpc", "--task", task, "--eval-episodes", "1", "--threads", "1", "--out", out];
    let small = ["--set", "seed_steps=100", "--set", "num_samples=32", "--set", "num_elites=4"];
    bench(&[&args[..], &small, extra].concat())
}

#[test]
fn tdmpc_and_sac_train_on_a_users_env_with_the_usual_rows() {
    let dir = tempdir("user-env", "train");
    for algo in ["tdmpc", "sac"] {
        let out = dir.join(algo);
        let run = train_briefly(&out, algo, "gym:myenvs:MyLine-v0", (300, 150, 2), 100);
        assert!(run.status.success(), "{algo}: {}", text(&run));
        let eval = std::fs::read_to_string(out.join("eval.csv")).unwrap();
        let rows: Vec<&str> = eval.lines().collect();
        assert_eq!(
            rows[0],
            "schema,suite,task,algo,seed,nominal_step,env_step,agent_step,episode,return,success,length,wall_s"
        );
        assert_eq!(rows.len(), 1 + 3 * 2, "{algo}: evaluations at 0, 150 and 300");
        assert!(rows[1..].iter().all(|r| r.starts_with(&format!("2,train,gym:myenvs:MyLine-v0,{algo},1,"))), "{eval}");
        let train = std::fs::read_to_string(out.join("train.csv")).unwrap();
        // TD-MPC evaluates after the episode that starts at each step, as its reference: one more.
        let episodes = if algo == "tdmpc" { 7 } else { 6 };
        assert_eq!(train.lines().count(), 1 + episodes, "{algo}: episodes of 50 steps");
    }
}

/// The Gymnasium env contract, both ways: the env is given an element of its action space
/// (an array of its dtype and shape, under TD-MPC and SAC alike), and what it returns is
/// checked where it enters (an action space without bounds, an observation of the wrong size,
/// a reward that is no number), each one message, no traceback, no panic.
#[test]
fn the_env_contract_holds_both_ways() {
    let dir = tempdir("user-env", "contract");
    for algo in ["tdmpc", "sac"] {
        let run = train_briefly(&dir.join(algo), algo, "gym:myenvs:ArrayLine-v0", (100, 100, 1), 50);
        assert!(run.status.success(), "{algo} gives the env arrays of its action space: {}", text(&run));
    }
    for (task, says) in [
        ("gym:myenvs:Unbounded-v0", "is unbounded in some dimension: the agents act in [-1, 1]"),
        (
            "gym:myenvs:ShortObs-v0",
            "returned an observation of 3 values at step 3 of the episode (0: its reset), but its observation space Box[2] has 2",
        ),
        (
            "gym:myenvs:VectorReward-v0",
            "gym:myenvs:VectorReward-v0 returned a reward of shape (2,) at step 1 of the episode",
        ),
        (
            "gym:myenvs:Forever-v0",
            "gym:myenvs:Forever-v0: an episode has run 10000 env steps without ending, and the env has no time limit",
        ),
        (
            "gym:myenvs:LoudFrames-v0@pixels",
            "gym:myenvs:LoudFrames-v0 rendered a frame of float32 with values in [0.0, 255.0]: a frame is uint8",
        ),
    ] {
        let out = bench(&["env-check", task, "--seed", "1"]);
        let message = text(&out);
        assert!(!out.status.success() && message.contains(says), "{task}: {message}");
        assert!(!message.contains("Traceback") && !message.contains("panicked"), "{task}: {message}");
    }
}

/// Episodes: a frame of floats in [0, 1] is scaled to bytes (not cast to a black image), and
/// episodes too short for TD-MPC's sequences fail the run with why, instead of a run that
/// never updates and reports success.
#[test]
fn float_frames_are_scaled_and_too_short_episodes_are_refused() {
    let floats = bench(&["env-check", "gym:myenvs:FloatFrames-v0@pixels,size=32", "--seed", "1"]);
    // The frame's first row is 0.5 in every channel: 128 as a byte.
    assert!(text(&floats).contains("(first: [128.0, 128.0, 128.0"), "{}", text(&floats));
    let dir = tempdir("user-env", "short");
    let run = train_briefly(&dir.join("tdmpc"), "tdmpc", "gym:myenvs:Blink-v0", (300, 300, 1), 100);
    let message = text(&run);
    assert!(!run.status.success(), "{message}");
    assert!(
        message.contains("gym:myenvs:Blink-v0: TD-MPC learns from sequences of horizon + 1 = 6 consecutive states")
            && message.contains("the last was 3 agent steps"),
        "{message}"
    );
    // A horizon whose sequences the episodes hold (3 steps, time-limited: horizon 2) learns.
    let out = dir.join("horizon-2");
    let learns = tiny_tdmpc("gym:myenvs:Blink-v0", &out, &["--env-steps", "300", "--set", "horizon=2"]);
    assert!(learns.status.success(), "{}", text(&learns));
    let train = std::fs::read_to_string(out.join("train.csv")).unwrap();
    assert!(train.lines().skip(1).any(|row| row.split(',').nth(10).is_some_and(|u| u != "0")), "it updated: {train}");
}

/// Seeds align where episodes end at different lengths: TD-MPC evaluates after the episode in
/// which each evaluation step falls, so the env steps of its evaluations differ per seed;
/// eval.csv records the nominal step (the multiple of eval_every) beside, and `report` aligns
/// the seeds on it, every point with both seeds.
#[test]
fn seeds_of_an_env_with_terminations_align_on_the_nominal_step() {
    let dir = tempdir("user-env", "uneven");
    let mut at_nominal: Vec<Vec<(String, String)>> = Vec::new();
    for seed in ["1", "2"] {
        let out = dir.join("runs").join(format!("seed_{seed}"));
        let run = tiny_tdmpc(
            "gym:myenvs:Uneven-v0",
            &out,
            &[
                "--seed",
                seed,
                "--env-steps",
                "400",
                "--eval-every",
                "100",
                "--set",
                "mlp_dim=32",
                "--set",
                "batch_size=32",
            ],
        );
        assert!(run.status.success(), "{}", text(&run));
        let eval = std::fs::read_to_string(out.join("eval.csv")).unwrap();
        // (nominal_step, env_step) of each evaluation
        let steps = eval.lines().skip(1).map(|row| {
            let columns: Vec<&str> = row.split(',').collect();
            (columns[5].to_string(), columns[6].to_string())
        });
        at_nominal.push(steps.collect());
    }
    let nominal = |rows: &[(String, String)]| rows.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(nominal(&at_nominal[0]), ["0", "100", "200", "300", "400"]);
    assert_eq!(nominal(&at_nominal[0]), nominal(&at_nominal[1]));
    assert_ne!(at_nominal[0], at_nominal[1], "the seeds' episodes end at other env steps: {at_nominal:?}");
    let report = dir.join("report");
    let out = bench(&["report", dir.join("runs").to_str().unwrap(), "--out", report.to_str().unwrap(), "--reps", "50"]);
    assert!(out.status.success(), "{}", text(&out));
    let aggregate = std::fs::read_to_string(report.join("aggregate.csv")).unwrap();
    // (env_step, n_seeds) of each point
    let points: Vec<(&str, &str)> = aggregate
        .lines()
        .skip(1)
        .map(|row| {
            let columns: Vec<&str> = row.split(',').collect();
            (columns[3], columns[4])
        })
        .collect();
    assert_eq!(points, [("0", "2"), ("100", "2"), ("200", "2"), ("300", "2"), ("400", "2")], "{aggregate}");
}

/// Every path below `dir`, sorted.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut paths = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            paths.extend(walk(&path));
        }
        paths.push(path);
    }
    paths.sort();
    paths
}
