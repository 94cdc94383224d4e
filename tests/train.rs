//! End-to-end runs of `tdmpc-bench train`: the run directory, learning, and resume.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// A reduced TD-MPC that learns Pendulum in a few minutes on 2 cores.
const SMALL: &[&str] = &[
    "--set",
    "seed_steps=1000",
    "--set",
    "num_samples=64",
    "--set",
    "num_elites=8",
    "--set",
    "batch_size=64",
    "--set",
    "mlp_dim=128",
    "--set",
    "enc_dim=64",
    "--set",
    "latent_dim=32",
    "--set",
    "iterations=4",
];

fn train(out: &Path, env_steps: u64, eval_every: u64, episodes: usize, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"));
    cmd.args(["train", "--task", "gym:Pendulum-v1", "--seed", "3", "--threads", "1"])
        .args(["--env-steps", &env_steps.to_string(), "--eval-every", &eval_every.to_string()])
        .args(["--eval-episodes", &episodes.to_string(), "--out"])
        .arg(out)
        .args(SMALL)
        .args(extra);
    cmd
}

fn csv(path: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| l.split(',').map(String::from).collect()).collect()
}

/// Rows without the wall-clock column, which no two runs share.
fn without_wall(rows: Vec<Vec<String>>) -> Vec<Vec<String>> {
    rows.into_iter()
        .map(|mut r| {
            r.pop();
            r
        })
        .collect()
}

/// Mean return of the evaluation at `env_step`.
fn eval_mean(rows: &[Vec<String>], env_step: &str) -> f64 {
    let returns: Vec<f64> = rows[1..].iter().filter(|r| r[5] == env_step).map(|r| r[8].parse().unwrap()).collect();
    assert!(!returns.is_empty(), "no evaluation at {env_step}");
    returns.iter().sum::<f64>() / returns.len() as f64
}

#[test]
fn tdmpc_learns_pendulum() {
    let dir = tempdir("learn");
    let out = train(&dir, 3000, 3000, 5, &[]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let eval = csv(&dir.join("eval.csv"));
    assert_eq!(
        eval[0].join(","),
        "schema,suite,task,algo,seed,env_step,agent_step,episode,return,success,length,wall_s"
    );
    assert_eq!(eval.len(), 1 + 2 * 5, "evaluations at 0 and 3000, 5 episodes each");
    let (before, after) = (eval_mean(&eval, "0"), eval_mean(&eval, "3000"));
    assert!(before < -800.0, "an untrained agent swings poorly: {before}");
    assert!(after > -400.0, "TD-MPC learns to swing up and balance: {before} -> {after}");

    let train_rows = csv(&dir.join("train.csv"));
    assert_eq!(train_rows.len(), 1 + 15, "15 episodes of 200 steps");
    assert_eq!(train_rows[4][10], "0", "no updates during seeding");
    assert_eq!(train_rows[5][10], "1000", "seeding ends with seed_steps updates at once");
    assert_eq!(train_rows[6][10], "200", "then one per agent step");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["config"]["num_samples"], "64");
    assert_eq!(manifest["versions"]["torch"], "2.15.0");
    assert!(dir.join("done").exists());
}

#[test]
fn a_killed_run_resumes_to_the_same_results() {
    let (whole, killed) = (tempdir("whole"), tempdir("killed"));
    let args: (u64, u64, usize) = (1400, 400, 2);
    let extra = ["--set", "seed_steps=400"];
    let status =
        train(&whole, args.0, args.1, args.2, &extra).stdout(Stdio::null()).stderr(Stdio::null()).status().unwrap();
    assert!(status.success());

    // Kill -9 soon after the second checkpoint, then run the same command again.
    let mut child =
        train(&killed, args.0, args.1, args.2, &extra).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let start = Instant::now();
    while csv_rows(&killed.join("eval.csv")) < 2 * args.2 + 1 && start.elapsed() < Duration::from_secs(600) {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!killed.join("done").exists(), "the run was killed before it finished");
    let status =
        train(&killed, args.0, args.1, args.2, &extra).stdout(Stdio::null()).stderr(Stdio::null()).status().unwrap();
    assert!(status.success());

    for file in ["eval.csv", "train.csv"] {
        let (a, b) = (without_wall(csv(&whole.join(file))), without_wall(csv(&killed.join(file))));
        assert_eq!(a, b, "{file}: a resumed run matches an uninterrupted one, with no row lost or doubled");
    }
    // A changed config is refused rather than mixed into the old run.
    let out = train(&killed, args.0, args.1, args.2, &["--set", "seed_steps=300"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("holds a run with config"));
}

fn csv_rows(path: &Path) -> usize {
    std::fs::read_to_string(path).map(|t| t.lines().count()).unwrap_or(0)
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("tdmpc-bench-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}
